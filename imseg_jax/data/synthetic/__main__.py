"""`python -m imseg_jax.data.synthetic`: runs `cli.main`. It lives in `cli` so that the package can
re-export it: runpy warns when a package has imported its own `__main__` before running it."""

import sys

from imseg_jax.data.synthetic.cli import main

if __name__ == '__main__':
  sys.exit(main())
