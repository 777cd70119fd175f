"""The project's experiments: the training configs (`experiments.configs`), the report and the
measurement scripts behind BUILD_NOTES.md (run as scripts, ``python experiments/report.py``)."""
