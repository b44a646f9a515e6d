import sys

from hrjax.cli import main

sys.exit(main())
