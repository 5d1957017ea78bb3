# Tiny re-implementation of the authors' BootstrappingMemory index bookkeeping (src/memory.py:134-163)
# on keras-rl 0.4.2's RingBuffer (positions relative to the oldest entry). No keras needed.
import numpy as np
rng = np.random.default_rng(0)
limit, K, p, M = 1000, 2, 0.5, 32
index_refs = [[] for _ in range(K)]
n = 0            # nb_entries (RingBuffer.length)
appended = 0     # absolute id of the next entry
start_abs = 0    # absolute id of the oldest entry
counts = np.zeros((K, 20000))
for step in range(20000):
    if n < limit:                      # memory.py:150
        if n > 2:                      # memory.py:152 (window_length + 1 = 2)
            for k in range(K):
                if rng.random() < p:
                    index_refs[k].append(n)
    # append
    if n < limit: n += 1
    else: start_abs += 1
    appended += 1
    if n > 3 and step > 1000:
        for k in range(K):
            pos = np.asarray(index_refs[k])[rng.integers(0, len(index_refs[k]), M)]
            np.add.at(counts[k], start_abs + pos, 1)   # absolute id of the entry at that relative position
# transitions that lived their whole life after the buffer was full
ids = np.arange(3000, 15000)
c = counts[:, ids]
print("lifetime draws per transition, member 0: mean %.1f, share never drawn %.3f" % (c[0].mean(), (c[0]==0).mean()))
print("corr(member0 draws, member1 draws) = %.3f" % np.corrcoef(c[0], c[1])[0,1])
print("share of transitions drawn by both members: %.3f" % ((c[0]>0)&(c[1]>0)).mean())
