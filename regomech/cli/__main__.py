"""``python -m regomech.cli``: the command line."""
import sys

from regomech.cli.main import main

sys.exit(main())
