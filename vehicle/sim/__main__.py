"""``python -m vehicle.sim SCENE.json --url URL ...``."""

import sys

from .cli import main

sys.exit(main())
