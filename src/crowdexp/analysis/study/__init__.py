"""A study preset's analysis, from its committed tables alone: recording ``final.csv`` and
``curves.parquet`` (tables), the convergence test of each run (convergence), contrasts between
choices (contrasts), the tables of its findings (cells) and ``findings.md`` (findings); its
figures are :func:`crowdexp.analysis.figures.study_figures`."""
