import sys

from amrd.cli.main import main

sys.exit(main())
