import sys

from services.world.node import main

sys.exit(main())
