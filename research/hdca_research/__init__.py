"""The research tooling of hdca-farm: tuning studies, the paper's reproduction and the run archive.

Not part of the product (python/hdca_farm is): it runs the hdca-farm binary and reads what its runs
wrote. Run its modules with research/ on PYTHONPATH, e.g. `python -m hdca_research.study PLAN.toml`,
or through scripts/study and scripts/reproduce. See research/README.md.
"""
