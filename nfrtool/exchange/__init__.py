"""Layer 2, exchange: the Mesh type and mesh formats, sequences, units, AU/ARKit names and weight files, glTF/USD/FBX rig files, the viewer page."""
