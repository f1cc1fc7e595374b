"""operator-console: the operator's side of teleassist.

``python -m teleassist_services.operator_console`` plays a scripted operator (:mod:`.service`), or with ``--web``
serves the
page a person teleoperates from (:mod:`.web`: the 3D view in :mod:`.scene`, the command loop in :mod:`.teleop`, the
pure jogging in :mod:`.jog`, plot helpers in :mod:`.display`, what it asks model-training to train in
:mod:`.training_client`; the REST client is :mod:`teleassist.training_client`).
"""
