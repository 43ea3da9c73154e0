"""Grid records (one fitted or sampled shape per .safetensors file) and the dataset manifest."""
