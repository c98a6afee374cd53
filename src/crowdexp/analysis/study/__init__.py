"""A study preset's analysis, from its committed tables alone: ``final.csv`` and
``curves.parquet`` (tables), the convergence test of each run (convergence), contrasts between
choices (contrasts), the tables of its findings (cells), ``findings.md`` (findings), and the
figures of ``crowdexp analyze study`` (figures)."""
