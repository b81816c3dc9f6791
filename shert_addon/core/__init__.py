"""Pure core of SHERT: numpy / torch / embreex only. Never imports bpy."""
