"""Human-pose forecaster (LSTM, Appendix A) and the nominal backend (pure modules, no Zenoh).

* :mod:`.paths`    scenario files (deploy/scenarios) and random training paths (A, B held out)
* :mod:`.lstm`     the Appendix A network, windows, min-max normalisation, training, numpy forward
* :mod:`.train`    ``python -m services.predictor.train --paths N --epochs E --seed S --out models/lstm``
* :mod:`.forecast` ``Predictor.forecast(history, t) -> Forecast(poses, source, warm)``; backends
  lstm, nominal, constant_velocity, hold
* :mod:`.evaluate` ``experiment_predictor(...)``: RMSE per step on realised A and B
* :mod:`.bench`    ``bench_predictor(repeats)``: forecast latency per backend
"""
