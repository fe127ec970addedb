import sys
from pathlib import Path

# hand-made shapes (tests/unit/shapes.py) importable as `shapes`
sys.path.insert(0, str(Path(__file__).parent))
