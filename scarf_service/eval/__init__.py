"""Evaluation: ATE (``ate``), reconstruction metrics (``recon``), chunk-wise evaluation (``chunks``)."""
