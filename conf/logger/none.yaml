# No logger (tests).
