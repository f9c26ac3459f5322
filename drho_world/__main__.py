import sys

from drho_world.cli import main

sys.exit(main())
