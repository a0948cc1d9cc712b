"""vla0 inside other evaluation harnesses. Each module imports its harness; nothing else in vla0 does.

- ``vla0.integrations.vla_eval``: a checkpoint as a model server of allenai's vla-eval
  (``pip install "vla0[vla-eval]"``; ``docs/vla-eval.md``).
"""
