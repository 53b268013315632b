"""Dataset sources behind one small protocol (:class:`ogmkit.sources.base.Source`); one module per dataset."""
