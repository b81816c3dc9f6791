"""Texture, the paper's stage 5: UV rasterisation (``uvmap``; SMPL-X UVs in ``uv_atlas``),
colour transfer from the scan (``transfer``), the seam-aware fill of unseen texels
(``fill``), calibrated photographs (``photo``) and diffusion inpainting (``diffusion``)."""
