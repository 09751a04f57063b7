import sys

from flowverify.cli import main

sys.exit(main())
