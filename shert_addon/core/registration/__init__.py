"""Registration, the paper's stages 1-3: the sub-template (``subdivision``, ``subtemplate``),
the target surfaces and their ray query (``targets``), semantic- and normal-based sampling
with culling (``sns``), hole completion and shard repair (``completion``, with its sparse
solves in ``sparse_solve``), skirt detection (``garments``) and the pipeline that runs them
in order (``pipeline``)."""
