"""The study: protocol (train on session 1, test on session 2), the SVM / RF / LR baselines, Table I, tables,
figures and report, and the fit of a model to recorded data with its report."""
