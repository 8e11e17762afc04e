import sys

from emboalign_viz.cli.main import main

sys.exit(main())
