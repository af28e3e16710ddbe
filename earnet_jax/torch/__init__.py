"""PyTorch side (the `torch` extra): the PyTorch EAR-Net and its weight mapping
(`modules`), checkpoint conversion and encoder import (`convert`)."""
