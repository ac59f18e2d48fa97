"""Files on disk: atomic writes (a temporary name, then a rename) and content digests."""
