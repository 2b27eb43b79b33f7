"""Data shipped with aflc-gym (installed as the package ``aflc_gym.data``).

- the synthetic benchmark set: ``manifest.json`` and one CSV per trial (see
  ``README.md`` here);
- ``real/``: real cat-soleus measurements digitized from published figures,
  with their provenance and licences (``real/PROVENANCE.md``).
"""

import importlib.resources
from pathlib import Path


def folder() -> Path:
    """This folder, wherever the package is installed."""
    return Path(str(importlib.resources.files(__name__)))
