"""pytest settings for ``pytest --doctest-modules src``.

The deprecated alias modules (``potmap.models.abhm.tiles``, ``potmap.models.bhm_full``,
``bhm_files``, ``placed_kernels``, ``bhm_kernel_map``, ``potmap.transport.repot``,
``potmap.transport.mapping``, ``potmap.evaluation.pipeline`` and ``.transfer``) warn when
imported and hold no examples of their own (their names are those of the modules they alias),
so the doctest run does not import them.
"""

collect_ignore = ["potmap/models/abhm/tiles.py", "potmap/models/bhm_full.py",
                  "potmap/models/bhm_files.py", "potmap/models/placed_kernels.py",
                  "potmap/models/bhm_kernel_map.py", "potmap/transport/repot.py",
                  "potmap/transport/mapping.py", "potmap/evaluation/pipeline.py",
                  "potmap/evaluation/transfer.py"]
