"""On the robot: ``export`` writes a trained run as one ONNX graph (needs torch);
``runtime`` scores with it on ONNX Runtime and never imports torch."""
