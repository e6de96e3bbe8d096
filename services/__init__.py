"""tgvo's shell around the model: settings, job store, HTTP API, Celery worker, CLI."""
