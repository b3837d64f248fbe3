# Datasets the pipelines read. Relative roots resolve against this file's folder.
# A dataset's identity (hashed into artifact ids) is its name, kind, version, split and log list, not its
# root: point `root` at your own copy (e.g. /data/av2) and the artifact ids stay the same.
schema_version: 1
datasets:
  av2-sample:
    kind: av2-sensor            # <root>/sensor/<split>/<log_id>/ as in the AV2 sensor dataset
    root: ../shared/data/av2-sample
    version: "excerpt-1"
    description: >-
      Real AV2 excerpt (CC BY-NC-SA 4.0, see its NOTICE.md): one labelled val frame pair, its unlabelled
      test twin, a one-sweep train log.
    splits: [train, val, test]
    unlabelled_splits: [test]
  av2:
    kind: av2-sensor
    root: /data/av2             # change to where your AV2 sensor download lives
    version: "1"
    splits: [train, val, test]
    unlabelled_splits: [test]
