"""Reading graph shards without this toolkit: pandas and h5py (format 3: docs/reading-shards.md).

python docs/examples/read_shards.py SHARD_DIR
"""

import json
import sys

import h5py
import numpy as np
import pandas as pd

shards = sys.argv[1]
with open(f"{shards}/shards.json") as fh:
    meta = json.load(fh)
relations = meta["vocabulary"]["relations"]

# pandas: one table per concern (a folder each), joined on take_idx
takes = pd.read_parquet(f"{shards}/parquet/takes")
nodes = pd.read_parquet(f"{shards}/parquet/nodes")
edges = pd.read_parquet(f"{shards}/parquet/edges")
take = takes.iloc[0]
frame0 = nodes[(nodes.take_idx == take.take_idx) & (nodes.frame == 0)]
print(take.take_id, "frame 0 node centres (m):")
print(frame0[["node", "x", "y", "z", "valid"]].to_string(index=False))
e = edges[(edges.take_idx == take.take_idx) & (edges.frame == 0)].iloc[0]
names = [r for i, r in enumerate(relations) if int(e.relations) >> i & 1]
print(f"node {e.subject} -> node {e.object}: {', '.join(names)}")

# h5py: one group per take with dense (T, N, ...) arrays; the root's attributes name them
with h5py.File(f"{shards}/graphs.h5", "r") as f:
    print("h5 arrays", dict(zip(f.attrs["arrays"], f.attrs["shapes"])))
    g = f[f.attrs["take_group"].format(take_id=take.take_id)]
    pos, edges_h5 = g["pos"][()], g["edges"][()]  # (T, N, 3), (T, N, N) uint16
    print("h5 pos", pos.shape, "edges", edges_h5.shape)
    assert np.allclose(pos[0], frame0[["x", "y", "z"]].to_numpy())
    assert edges_h5[0, e.subject, e.object] == e.relations
