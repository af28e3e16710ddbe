"""The paper's evaluation protocol: the engine, one module per setup of evaluate.py,
metrics, tables, figures, and the classical SIFT baseline."""
