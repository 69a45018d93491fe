"""The estimate, the paper's stages: eq. 1 matching, initial poses, consistency (eq. 2), optimisation (eq. 4), and their drivers."""
