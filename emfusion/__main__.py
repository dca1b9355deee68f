import sys

from emfusion.cli import main

sys.exit(main())
