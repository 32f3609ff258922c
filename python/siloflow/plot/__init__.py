"""Figures people would rather look at than read. Every figure has labelled axes with units,
error bars where the error is known, and a legend.

==================  ==============================================================
module              draws
==================  ==============================================================
``style``           the shared style: pyplot on Agg, ``errorbar``, ``finish``, ``save``
``particles``       mixing pictures, runs side by side, overlap close-ups
``analyses``        each analysis's figure (``draw_*`` on an Axes, ``*_figure`` saved)
``run``             the figures of one finished run (``run_figures``)
``chapter``         the thesis chapter's figures 2-2 to 2-10
==================  ==============================================================
"""
