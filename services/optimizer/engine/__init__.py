"""The engine: the paper's search (core), L_opt in numpy and torch, the fused CPU kernel, the input checks."""
