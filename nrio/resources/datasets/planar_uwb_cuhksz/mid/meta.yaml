planar: true
height: 0.964
source: Planar UWB dataset, CUHK-SZ (H. Jiang et al., ICRA 2023), MIT License
track: mid
