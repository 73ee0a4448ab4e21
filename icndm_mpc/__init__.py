"""icndm-mpc."""
