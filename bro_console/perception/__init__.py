"""Attachment perception: the PointNet classifier ensemble, its training data and training (SPEC section 3).

Modules: ``model`` (stacked PointNet members), ``ensemble`` (``AttachmentEnsemble``: batched inference,
shipped weights), ``observations`` (occlusion mask and the SBHM dataset D), ``datagen`` (simulated
training examples on disk), ``training`` (the training recipe and test metrics).
"""
