import sys

from regnet_pl.cli import main

sys.exit(main())
