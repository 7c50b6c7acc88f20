"""``python -m doe_mpc_cvx run ...``: see :mod:`doe_mpc_cvx.cli`."""

import sys

from .cli import main

sys.exit(main())
