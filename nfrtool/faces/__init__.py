"""Layer 3, faces: the ICT FaceKit rig and templates, procedural test faces, training augmentation."""
