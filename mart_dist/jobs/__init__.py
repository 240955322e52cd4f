"""One driver per job (``mart <job>``): each reads its typed config and composes the layers below."""
