"""``python -m rig.cli``: the same as the ``lightrig`` command."""
import sys

from rig.cli.main import main

sys.exit(main())
