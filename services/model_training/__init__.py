"""The model-training service: demonstrations in over REST, TP-GMM task models out, active models on Zenoh.

Run it with ``python -m teleassist_services.model_training`` (or ``teleassist serve model-training``); see
:mod:`teleassist_services.model_training.service` for the wiring and :mod:`teleassist_services.model_training.api` for
the REST API.
"""
