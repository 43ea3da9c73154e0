"""ONNX export of a trained denoiser and the torch-free onnxruntime sampler."""
