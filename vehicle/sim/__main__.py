"""``python -m vehicle.sim SCENE.json --url URL ...``."""

import sys

from .core import main

sys.exit(main())
