"""A simulator worker process for the runtime-backed vector env (`MazeVectorEnv(workers=W)`):
`python -m qphil._worker ARGS` serves the runtime's messages as `qphil sim-worker ARGS` does."""

import sys

from qphil import _qphil

if __name__ == "__main__":
    sys.exit(_qphil.serve_worker(sys.argv[1:]))
