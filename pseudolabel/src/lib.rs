//! Batch pseudo-labelling with a three-seed ONNX ensemble (frames → infer → filter → write).
