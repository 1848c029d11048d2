"""``python -m nfrtool.cli`` (and ``torchrun ... -m nfrtool.cli train``)."""
from . import main

main()
