import sys

from services.driver.node import main

sys.exit(main())
