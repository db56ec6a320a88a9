"""Config files into the typed dataclasses of each component: see :mod:`.loader`."""
