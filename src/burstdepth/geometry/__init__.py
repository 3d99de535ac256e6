"""Pure maths: rotations, pinhole cameras. No I/O."""
