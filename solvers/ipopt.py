"""The IPOPT backend lives in solvers/nlpsol/ipopt.py (the CasADi nlpsol family); this name stays for the
modules that import it from here (solvers/dompc.py)."""

from solvers.nlpsol.ipopt import IpoptOptions, IpoptSolver  # noqa: F401
