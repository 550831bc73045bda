"""Analysis of recordings: KPIs, falls, state-estimate scores, comparisons and plots."""
