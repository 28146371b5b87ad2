"""The add-on's pure core: bundle loading and validation, the body model, pose features and
decoding. Depends on numpy (and onnxruntime to run networks); never on bpy or torch."""
