import sys

from services.sampler.service import main

sys.exit(main())
