import sys

from drho_agent.cli import main

sys.exit(main())
