"""key rotation lineage, a team's points budget per job

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-20 16:00:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('teams', schema=None) as batch_op:
        batch_op.add_column(sa.Column('quota_job_points', sa.BigInteger(), nullable=True))
    with op.batch_alter_table('api_keys', schema=None) as batch_op:
        batch_op.add_column(sa.Column('lineage_id', sa.String(length=36), nullable=True))
        batch_op.create_index(batch_op.f('ix_api_keys_lineage_id'), ['lineage_id'],
                              unique=False)
    # existing keys: follow rotated_from_id back to the first key of each chain
    bind = op.get_bind()
    rows = bind.execute(sa.text("SELECT id, rotated_from_id FROM api_keys")).all()
    parent: dict[str, str | None] = {row[0]: row[1] for row in rows}
    for key_id in parent:
        root, seen = key_id, {key_id}
        while (up := parent.get(root)) and up in parent and up not in seen:
            root = up
            seen.add(root)
        bind.execute(sa.text("UPDATE api_keys SET lineage_id = :root WHERE id = :id"),
                     {"root": root, "id": key_id})


def downgrade() -> None:
    with op.batch_alter_table('api_keys', schema=None) as batch_op:
        batch_op.drop_index(batch_op.f('ix_api_keys_lineage_id'))
        batch_op.drop_column('lineage_id')
    with op.batch_alter_table('teams', schema=None) as batch_op:
        batch_op.drop_column('quota_job_points')
