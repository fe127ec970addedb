"""uploads.preview*: the top-down preview the projector renders at commit

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-20 19:20:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('uploads', schema=None) as batch_op:
        batch_op.add_column(sa.Column('preview_state', sa.String(length=16), nullable=True))
        batch_op.add_column(sa.Column('preview', sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column('preview_error', sa.Text(), nullable=True))
        batch_op.add_column(sa.Column('preview_sent_at', sa.DateTime(timezone=True),
                                      nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('uploads', schema=None) as batch_op:
        batch_op.drop_column('preview_sent_at')
        batch_op.drop_column('preview_error')
        batch_op.drop_column('preview')
        batch_op.drop_column('preview_state')
