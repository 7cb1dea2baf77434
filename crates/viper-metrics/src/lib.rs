//! Place-recognition metrics: recall at 100% precision, recall@k, continual-learning AP/BWT/FWT. No tensor dependency.
