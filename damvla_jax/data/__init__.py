"""Open X-Embodiment RLDS data for DAM-VLA (SPEC §2), read through Grain without TensorFlow.

Modules:
  tfrecord     the TFRecord frame format (length, data, masked CRC32C checksums).
  rlds         readers: random-access TFRecord / ArrayRecord episode sources, the episode parser.
  rlds_writer  write TFDS-prepared RLDS directories (TFRecord or ArrayRecord) from numpy episodes.
  transforms   the per-dataset standardisation registry (bridge_dataset, fractal20220817_data).
  stats        q01/q99/mean/std/min/max statistics, cached; `python -m damvla_jax.data.stats`.
  images       JPEG decode, resize, seeded augmentation.
  pipeline     the Grain pipeline producing `damvla_jax.batch` batches; mixtures; global batches.
"""
