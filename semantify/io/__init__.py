"""Files on disk: atomic writes, output folders, the JSON schema layer."""
