"""The benchmark suite behind `spotter bench`: the paper's tables (III, IV, database cost) on the simulator.

`suites` names the settings (hloc-style configuration dicts), `baselines` the non-Spotter methods, `runner`
builds or reuses cities, databases, sequences and runs, and `report` writes results.json, results.md and plots.
"""
