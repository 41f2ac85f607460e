import sys

from baku.cli import main

sys.exit(main())
