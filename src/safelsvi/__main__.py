import sys

from safelsvi.cli import main

sys.exit(main())
