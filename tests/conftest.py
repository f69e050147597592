"""One BLAS thread in the test process, as every service and experiment worker runs
(services.runtime.affinity.BLAS_THREADS): set before any test module loads numpy, so that an
in-process episode and the same episode over the services compute alike."""
import os

from services.runtime.affinity import one_blas_thread

one_blas_thread(os.environ)
