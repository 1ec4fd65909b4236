"""The evaluations behind docs/results: the paper's tables, each a function of a frozen options dataclass.

- `orca.py`: the ORCA baseline against ETH/UCY and ORCA-Maps ground truth (`eval orca`);
- `trace.py`: Table 1, TRACE's guidance on ORCA-Maps (`eval trace --table orca`); `trace_real.py`: a Table 2
  analog on ETH/UCY (`eval trace --table real`); `trace_problems.py`: their planning problems and scores;
- `pacer.py`: plans followed by the physics tracker, Table 3 settings (`eval pacer`); `system.py`: the closed
  loop, Tables 3 and 4 (`eval system`);
- `report.py`: formatting, writing, and the paper's own numbers.

Library code takes every path it reads or writes as an option; `cli.py` parses the command line and gives
the repository's defaults (cache/, docs/results/).
"""
