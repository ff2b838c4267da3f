"""The vehicle domain: highway-env driving with the shared learner, explainer and reports.

``cds vehicle train|collect|evaluate|explain|report`` (see docs/vehicle.md).
"""
