"""The release tools: what checks, describes, exports and ships a built corpus.

A corpus that :mod:`datagen.build` wrote is verified against its manifest and its episodes
(:mod:`~datagen.release.verify`), summarised (:mod:`~datagen.release.info`) into the dataset
card (:mod:`~datagen.release.card`), exported as Parquet shards with their Croissant description
(:mod:`~datagen.release.export`), given the reference checkpoints
(:mod:`~datagen.release.checkpoints`), and published to a folder, S3 or the Hugging Face Hub
(:mod:`~datagen.release.publish`).
"""
