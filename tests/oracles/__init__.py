"""Independent references the compiled kernels are tested against: the same rules written plainly
(numpy, struct), never used by the product."""
