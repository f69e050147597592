import sys

from services.bridge.service import main

sys.exit(main())
