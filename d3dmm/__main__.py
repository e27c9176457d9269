import sys

from d3dmm.cli.main import main

sys.exit(main())
