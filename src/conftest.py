"""pytest settings for ``pytest --doctest-modules src``.

The deprecated alias module ``potmap.models.abhm.tiles`` warns when imported and holds no
examples of its own (its names are those of ``potmap.models.abhm.regions``), so the doctest run
does not import it.
"""

collect_ignore = ["potmap/models/abhm/tiles.py"]
