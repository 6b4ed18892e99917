import os
import sys
from pathlib import Path

# pymavlink reads this at import time; every test process speaks MAVLink 2.
os.environ.setdefault("MAVLINK20", "1")

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
