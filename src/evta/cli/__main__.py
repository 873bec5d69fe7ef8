"""``python -m evta.cli COMMAND ...`` (also ``accelerate launch -m evta.cli train-dist ...``)."""

import sys

from evta.cli import main

sys.exit(main())
