"""Tools that are not the paper: benchmarks (bench), the sweeps that train every table's runs (sweep),
and two diagnostics of the intersection (collisions, information). Run from the repository root:

    python -m tools.bench env        python -m tools.sweep table1 --dry-run
    python -m tools.collisions ...   python -m tools.information ...
"""
