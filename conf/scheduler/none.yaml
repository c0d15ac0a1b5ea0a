# No scheduler: constant learning rate.
