"""Result files written from arrays (``gltf_writer``: glTF / GLB without Blender's exporter)."""
