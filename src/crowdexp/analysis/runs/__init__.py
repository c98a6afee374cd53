"""Run directories into tables and figures: every run (training and sweep) as one table
(table), a run's final values, the one definition every table and figure uses (final_values),
and the figures ``crowdexp figures`` draws from them (figures)."""
