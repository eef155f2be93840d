"""The validation simulator (SPEC section 6), Python on top of the core: so far the
multi-layer frozen-flow atmosphere."""
