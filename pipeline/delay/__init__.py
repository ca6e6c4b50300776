"""Delay estimation at the operator station: what the station observes of the link (`link`), the estimators
a network engineer would use (`baselines`), and the Bayes-optimal predictor of the synthetic regimes
(`oracle`). The GRU that corrects the best baseline is `pipeline.nn.delay_rnn`."""
