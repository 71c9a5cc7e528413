"""``python -m ppl_ood.cli``: the ``ppl-ood`` command."""

import sys

from ppl_ood.cli import main

sys.exit(main())
