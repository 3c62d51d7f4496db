import sys

from genls_cli.selfcheck.cli import main

sys.exit(main())
