"""Built-in denoisers: a 3D U-Net on the grid's lattice and a message-passing network."""
