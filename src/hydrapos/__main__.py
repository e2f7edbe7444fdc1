import sys

from hydrapos.cli import main

sys.exit(main())
