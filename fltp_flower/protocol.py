"""Message types and record keys shared by the ServerApp strategy and the ClientApp (one place, no drift).

Every reply carries the client's stable id (its partition id) under CLIENT_ID; only weights and scalars leave
a client.
"""

from __future__ import annotations

DESCRIBE = "query.describe"  # -> client-id, num-examples, feature-min[4], feature-max[4]; config: city
COMPLEXITY = "query.complexity"  # config: feature-min/max, s -> client-id, kappa-mean
VALUES = "query.values"  # arrays + config: keys -> client-id, num-examples, one metric per key
TRAIN = "train"  # arrays + config: server-round, seed -> arrays + client-id, loss, num-examples, duration-s
EVALUATE = "evaluate"  # arrays -> client-id, num-examples, local validation metrics

CLIENT_ID = "client-id"
NUM_EXAMPLES = "num-examples"
FEATURE_MIN = "feature-min"
FEATURE_MAX = "feature-max"
SCALE = "s"
KAPPA_MEAN = "kappa-mean"
KEYS = "keys"  # comma-separated value names asked for in a VALUES query
CITY = "city"
LOSS = "loss"
DURATION = "duration-s"
SERVER_ROUND = "server-round"
SEED = "seed"
PROXIMAL_MU = "proximal-mu"  # train config from Flower's FedProx: the proximal term's weight

# Reasons the server records for a reply it did not get (`/fl/round/failures`): an error reply ("error <code>:
# <reason>") or none before the timeout. A study run with either is not taken as a result (`lost_replies`).
ERROR_REPLY = "error"
NO_REPLY = "no reply before the timeout"
LOST_REPLY_PREFIXES = (f"{ERROR_REPLY} ", NO_REPLY)
