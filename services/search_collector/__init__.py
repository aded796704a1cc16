"""The search_collector service."""
