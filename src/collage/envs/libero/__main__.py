"""`python -m collage.envs.libero [--check] [--force]`: install LIBERO (what `make libero` runs).

See `collage.envs.libero.install` for what it installs and why with `--no-deps`.
"""

import sys

from collage.envs.libero.install import main

sys.exit(main())
