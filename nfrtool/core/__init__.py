"""Layer 0, core: exception types and messages, every file write, paths and the FaceKit, progress, the content-keyed cache."""
