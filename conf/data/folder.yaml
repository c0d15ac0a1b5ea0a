# Any dataset in the generic format (docs/data_format.md): a directory of sequence directories.
# Entries may slice a sequence by fractions of its steps: "name[0:0.85]".
root: ???
train: []
val: []
test: []
cache: true   # binary cache of parsed CSVs ($NRIO_CACHE_DIR, default ~/.cache/nrio)
