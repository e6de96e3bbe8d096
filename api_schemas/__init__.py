"""The public contract of tgvo (pydantic models only)."""
