"""The paper's experiments (Table III, Figs. 6-7, the b-sweep, the HAM primitive set), one script each.

They import from `hapticjax`, never the reverse. Run them as `python experiments/<name>.py` (or through
the Makefile: `make table3`, `make figures`, `make sweep`, `make ham`); see docs/experiments.md.
What the scripts share is split by job: `script` (one-line errors, exit status, device setup), `args`
(argument types, the budget options and their Config), `provenance` (command, machine, date),
`rundirs` (training and reading run directories), `snapshots` (the checkpoints Fig. 7 keeps) and
`report` (statistics over seeds, table rows, markdown and JSON).
"""
