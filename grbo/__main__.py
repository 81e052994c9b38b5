import sys

from grbo.cli.main import main

sys.exit(main())
