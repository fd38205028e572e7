"""The ``spider-deploy`` commands: one module per command (or group), on top of everything.

Each module parses its options, calls the package faces (:mod:`retarget`,
:mod:`hardware`, :mod:`calibration`, the base and :mod:`spider_deploy.viz`) and prints.
Nothing below imports this package; :mod:`spider_deploy.cli` wires the modules by name.

* :mod:`~spider_deploy.commands.app` -- ``demo``: every stage on the embedded default demo;
* :mod:`~spider_deploy.commands.retarget` -- ``retarget``;
* :mod:`~spider_deploy.commands.hw` -- ``check``, ``dry-run``, ``play``;
* :mod:`~spider_deploy.commands.hand` -- ``hand info``;
* :mod:`~spider_deploy.commands.view` -- ``view``;
* :mod:`~spider_deploy.commands.batch` -- ``batch`` (its library: :mod:`~spider_deploy.commands.batching`).
"""
