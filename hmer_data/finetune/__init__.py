"""Phase 2 of the hybrid strategy: PPO fine-tuning of the experts (``hmer-finetune``)."""
