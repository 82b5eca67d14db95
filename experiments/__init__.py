"""The paper's experiments (Table III, Figs. 6-7, the b-sweep, the HAM primitive set), one script each.

They import from `hapticjax`, never the reverse. Run them as `python experiments/<name>.py` (or through
the Makefile: `make table3`, `make figures`, `make sweep`, `make ham`); see docs/experiments.md.
"""
