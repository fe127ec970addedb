"""sites.pending_survey_upload_id: an upload being indexed for a site, its survey once indexed

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-21 02:40:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0007'
down_revision = '0006'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('sites', schema=None) as batch_op:
        batch_op.add_column(sa.Column('pending_survey_upload_id', sa.String(length=36),
                                      nullable=True))
        batch_op.create_foreign_key(batch_op.f('fk_sites_pending_survey_upload_id_uploads'),
                                    'uploads', ['pending_survey_upload_id'], ['id'],
                                    ondelete='SET NULL')
    # before this revision a site's survey was set when its index job was submitted: one
    # whose index has not succeeded is only waiting for it
    op.execute("UPDATE sites SET pending_survey_upload_id = survey_upload_id, "
               "survey_upload_id = NULL WHERE survey_upload_id IS NOT NULL AND NOT EXISTS "
               "(SELECT 1 FROM jobs WHERE jobs.kind = 'index' AND jobs.state = 'succeeded' "
               "AND jobs.upload_id = sites.survey_upload_id)")


def downgrade() -> None:
    with op.batch_alter_table('sites', schema=None) as batch_op:
        batch_op.drop_constraint(batch_op.f('fk_sites_pending_survey_upload_id_uploads'),
                                 type_='foreignkey')
        batch_op.drop_column('pending_survey_upload_id')
