"""``python -m nfrtool.cli`` (and ``torchrun ... -m nfrtool.cli train``)."""
from nfrtool.cli import main

main()
