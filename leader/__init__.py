"""leader package."""
