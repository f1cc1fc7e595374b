"""The REST API (FastAPI) of the model-training service, under ``/api/v1``."""
