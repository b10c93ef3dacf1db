"""The dataset stage: generate (write), read and merge, shards, re-scoring, engines."""
