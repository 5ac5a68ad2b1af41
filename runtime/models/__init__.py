"""The bundle of ONNX graphs and the parts that run them: codec, decoders, material head, engines."""
