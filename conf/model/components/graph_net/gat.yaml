# UG's graph network: per-type MLP encoders, GAT layers (HeteroConv of GATConv), pose head.
# A partial: RangingOdometry supplies the input sizes of its variant.
_target_: nrio.models.uwb_gat.UWBGraphNet
_partial_: true
hidden: 64     # width of node embeddings
layers: 4      # GAT layers (the paper: 4)
heads: 4       # attention heads per GATConv, concatenated to `hidden`
dropout: 0.0   # attention dropout
aggr: sum      # how HeteroConv merges messages of different edge types
