# Any dataset in the generic format (docs/data_format.md): a directory of sequence directories.
# Entries may slice a sequence by fractions of its steps: "name[0:0.85]".
root: ???
train: []
val: []
test: []
cache: true   # binary cache of parsed CSVs ($NRIO_CACHE_DIR, default ~/.cache/nrio)
# Asynchronous ranges (a radio that ranges one anchor at a time): assemble steps at this rate
# (Hz), each holding every pair's latest range at most resample_max_age_s old (a causal hold,
# docs/data_format.md). null: the steps are the ranges' own timestamps.
resample_hz: null
resample_max_age_s: 0.25  # s: a little above one polling cycle of the radio
