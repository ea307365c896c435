import sys

from vimex_jax.cli import main

sys.exit(main())
