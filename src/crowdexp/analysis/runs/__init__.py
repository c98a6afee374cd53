"""Runs into tables: the run table and the curves table, one schema whatever the source (run
directories, a study's committed tables, a sweep's trials) (table), a run's final values, the
one definition every table and figure uses (final_values), and a run's trajectory pictures,
``crowdexp render`` (render)."""
