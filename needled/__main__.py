import sys

from needled.cli import main

sys.exit(main())
