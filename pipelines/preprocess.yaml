# Preprocess settings. Defaults follow the official av2 label recipe; every key is part of the artifact id.
preprocess:
  dataset: av2-sample            # a dataset declared in data_manifest.yaml (--dataset overrides)
  split: val                     # --split overrides
  ground_height_threshold_m: 0.3 # av2: ground if |z - h(x,y)| <= 0.3 m, or below the surface
  cuboid_expansion_m: 0.2        # av2: cuboids grow 0.2 m in length and width before the interior test
  nonfinite_points: drop         # drop | error: points with NaN/inf coordinates
  compression: blosc2-lz4        # blosc2-lz4 | blosc2-zstd | gzip | lzf | none (bench/codecs.py)
  compression_level: 1           # gzip only
