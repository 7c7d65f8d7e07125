"""The long-running controller service and its local API."""
