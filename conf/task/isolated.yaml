# §5.3.1: random reachable targets (eval n_test of them)
name: isolated
