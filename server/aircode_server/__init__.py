"""aircode-db server: AirCode object encoder + SQLite/FAISS store + HTTP API."""
__version__ = "0.1.0"
