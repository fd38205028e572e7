"""``spider-deploy batch``'s library: many demos through retarget → check → dry-run on Ray.

The command (:mod:`spider_deploy.commands.batch`) parses and prints; the parts it uses:

* :mod:`.jobs` -- the demos of a folder (and the embedded default demo) × seeds as jobs,
  their settings' hash (:func:`~.jobs.config_hash`), the groups that share a Warp launch;
* :mod:`.manifest` -- ``OUT_DIR/manifest.jsonl``: one record per finished attempt, appended
  as one ``fsync``-ed line; what a rerun skips, retries or gives up on (:func:`~.manifest.plan_resume`);
* :mod:`.work` -- one task's work (no Ray in it): retarget (the :mod:`retarget` face; a
  group of demos in one MuJoCo Warp launch with ``retarget_group_to_files``), the
  pre-flight and the dry-run (the :mod:`hardware` face), outputs published atomically;
* :mod:`.cluster` -- Ray: a local cluster sized for the machine or an existing one, one
  task per job or group, a worker that dies recorded as that task's failure;
* :mod:`.summary` -- rates, frames per second overall / per host / per GPU, the table.
"""
