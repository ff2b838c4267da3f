"""Cohorts: the MIMIC-style tables of a cohort and its variable catalog.

``catalog`` (variables, units, actions), ``generate`` (the synthetic cohort), ``importers``
(a user's own data), ``validate`` (the checks every cohort passes), ``store`` (the cohort
folder on disk: ``load_cohort``, ``write_cohort``) and ``info``. The package imports none of
them itself, so that ``cds.cohort.catalog`` stays a light import for the simulator.
"""
