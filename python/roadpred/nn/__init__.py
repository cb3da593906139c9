"""Neural-network building blocks shared by the models (the connectivity Filter, graph blocks)."""
