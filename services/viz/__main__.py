import logging
import os
import sys

from services.viz.service import main

code = main()
logging.shutdown()
sys.stdout.flush()
sys.stderr.flush()
os._exit(code)  # native threads (Zenoh, torch, BLAS) must not hang interpreter shutdown
