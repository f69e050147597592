"""CVAE candidate sampler (Section 4.2, Algorithm 2). Built in the sampler issue."""
