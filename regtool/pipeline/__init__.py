"""The middle of every registration: backends propose candidate poses, one selection stage
verifies, refines and picks, and the returned pose's confidence is computed once.

The walk of one ``regtool.register(query, ref, method=...)`` call:
1. api: validate, load the method's backends and its recipe's pool members (once), prepare the
   two views, build the ``Verification`` (the caller's verifier / score_rel / score).
2. ``run_method``: the recipe's sources propose (``Backend.propose``); for cvsi the model's
   learned candidates, the early stop, and the pool members on threads (``run._run_learned``;
   every candidate of a member with ``Backend.pool_candidates``, its first otherwise) beside the
   model's candidates with the roles swapped (``Recipe.reverse``).
3. ``SelectionStage.select``: verifier scores, the best ``refine_top`` distinct candidates
   refined (kept where the score rises; those of a ``Backend.refined_candidates`` member are
   left as they came), the pick, its consensus terms and in-set probability.
4. A method list: its members' picks through the same ``select`` (``run_list``).
5. ``finish_result``: ``register(refine=...)`` checked by the same verifier, the returned pose's
   verification and confidence (once), fitness and inlier RMSE.

Layering: this package sits above ``regtool.backends`` and below ``regtool.api``; torch loads only
with the learned backends (imports of ``regtool.backends.cvsi`` stay inside functions here).
"""
from regtool.pipeline.run import Recipe, finish_result, recipe_for, register_encoded, run_list, run_method
from regtool.pipeline.selection import Selection, SelectionStage, Verification

__all__ = ["Recipe", "Selection", "SelectionStage", "Verification", "finish_result", "recipe_for",
           "register_encoded", "run_list", "run_method"]
