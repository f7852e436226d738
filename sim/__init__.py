"""DART simulator of SUPERball v2. Imports dartpy lazily, only where a world is built;
needs the package's ``sim`` extra (``onboard.extras``: without it, a clear line instead)."""

from onboard.extras import require

require("sim", what="the simulator (sim, python -m sim.*)")
