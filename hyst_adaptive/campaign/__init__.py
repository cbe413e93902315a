"""Fault campaigns: one scenario swept over grids or random draws of its fields, run by a
vectorised batch engine, locally or on a dask cluster, into a results table (docs/campaigns.md).

spec.py (the validated campaign spec and its rows), engine.py (the batch engine: runs sharing a
scenario structure advanced together, numpy over the run axis), runner.py (batches, local or
dask execution, resume), results.py (parquet, campaign.json, summary, maps, HTML report)."""
