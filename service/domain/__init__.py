"""The domain: shapes, their files, their discrete representations, metric specifications
and errors. Pure numpy and pydantic: no device, no storage, no HTTP."""
