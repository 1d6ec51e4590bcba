"""The CasADi nlpsol backends on one multiple-shooting NLP (build.py): IPOPT, FATROP, sqpmethod.

Each module registers its record on import (IPOPT first: the reference leads every list).
"""

from solvers.nlpsol import ipopt  # noqa: F401, I001 - registers "ipopt"
from solvers.nlpsol import fatrop, sqpmethod  # noqa: F401 - register "fatrop", "casadi-sqp"
