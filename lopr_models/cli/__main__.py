"""``python -m lopr_models.cli ...`` (what ``torchrun ... -m lopr_models.cli train ...`` runs)."""
from . import main

main()
