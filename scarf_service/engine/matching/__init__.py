"""Sparse feature matching behind one protocol (``sift``, ``lightglue``) and pose-aware verification."""
