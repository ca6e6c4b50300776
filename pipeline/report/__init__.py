"""Reports for people: plots, model cards and dataset cards."""
