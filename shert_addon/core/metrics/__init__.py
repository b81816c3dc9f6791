"""How a result is judged: distances, Chamfer, normal consistency and mesh quality
(``measures``), and the picture per run (``preview``, with its labels and PNG writer in
``picture``)."""
