"""The HTTP layer: routers by resource and problem+json errors. No math lives here."""
